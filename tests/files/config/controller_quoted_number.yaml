# expect-key: force_bound
# expect: remove the quotes
mass: 0.1
force_bound: "1.0"
