# expect-key: law
# expect: expected a mapping
mass: 0.1
force_bound: 1.0
law: 0.6
