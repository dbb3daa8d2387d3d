# expect-key: alpha
# expect: did you mean 'law.alpha'
mass: 0.1
force_bound: 1.0
alpha: 0.6
