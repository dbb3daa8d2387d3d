# expect-key: law.alpha
# expect: expected a number
mass: 0.1
force_bound: 1.0
law: {alpha: fast}
