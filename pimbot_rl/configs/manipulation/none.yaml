# no manipulation: every agent is a benign LIO learner
name: none
