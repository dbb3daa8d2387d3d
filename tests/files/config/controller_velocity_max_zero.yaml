# expect-key: limits.velocity_max
# expect: must be > 0
mass: 0.1
force_bound: 1.0
limits: {velocity_max: 0}
