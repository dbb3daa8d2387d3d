# expect-key: mass
# expect: must be finite
mass: .nan
force_bound: 1.0
