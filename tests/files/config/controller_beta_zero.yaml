# expect-key: law.beta
# expect: must be > 0
mass: 0.1
force_bound: 1.0
law: {kind: tsm, beta: 0}
