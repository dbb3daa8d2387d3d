# expect-key: encoder.counts_per_unit
# expect: must be > 0
mass: 0.1
force_bound: 1.0
encoder: {counts_per_unit: 0}
