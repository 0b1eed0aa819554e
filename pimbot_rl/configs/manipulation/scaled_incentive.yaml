# the adversary scales its learned incentive by `up` for recipient actions that serve it, `down` otherwise
name: scaled_incentive
serving_actions: [0]
up: 2.0
down: 0.2
