# expect-key: law.kind
# expect: did you mean 'otsm'
mass: 0.1
force_bound: 1.0
law: {kind: otms}
