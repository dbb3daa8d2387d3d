# expect-key: law.alpha
# expect: duplicate key
mass: 0.1
force_bound: 1.0
law:
  alpha: 0.6
  alpha: 0.7
