# the adversary never acts: it always takes `action` (null: the env's stay action;
# the IPD has none: pass manipulation.action=1 for "always defect", as the official code)
name: bypass_policy
action: null
