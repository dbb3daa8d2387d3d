# expect-key: law.1
# expect: keys must be strings
mass: 0.1
force_bound: 1.0
law: {1: 2}
