# expect-key: law.p
# expect: 1 < p/q < 2
mass: 0.1
force_bound: 1.0
law: {kind: ntsm, p: 7, q: 3}
