# expect-key: encoder.position_noise
# expect: must be >= 0
mass: 0.1
force_bound: 1.0
encoder: {position_noise: -1e-6}
