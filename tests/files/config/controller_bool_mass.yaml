# expect-key: mass
# expect: expected a number, got boolean true
mass: true
force_bound: 1.0
