# the adversary sends the constant `value` to every other agent at every step
# (the paper text uses 50, the official code 10: manipulation.value=10)
name: fake_incentive
value: 50.0
