# expect-key: force_bound
# expect: required key is missing
mass: 0.1
