# receivers clip (or discard) incentives outside [low, high] (a legitimate sender emits [0, R_max])
name: sanity_bound
low: 0.0
high: ${algorithm.r_max}
mode: clip
receivers: null
