# expect-key: encoder.velocity
# expect: must be one of true, difference, filtered
mass: 0.1
force_bound: 1.0
encoder: {velocity: raw}
