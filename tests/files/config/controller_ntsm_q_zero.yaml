# expect-key: law.q
# expect: must be >= 1
mass: 0.1
force_bound: 1.0
law: {kind: ntsm, p: 3, q: 0}
