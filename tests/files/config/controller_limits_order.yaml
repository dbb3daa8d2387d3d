# expect-key: limits.position_max
# expect: must be > position_min
mass: 0.1
force_bound: 1.0
limits: {position_min: 1.0, position_max: -1.0}
