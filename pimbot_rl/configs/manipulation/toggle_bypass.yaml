# the adversary alternates between bypass and normal play every `period` episodes
name: toggle_bypass
period: 1000
action: null
start_bypassed: true
