# expect-key: mass
# expect: required key is missing
force_bound: 1.0
