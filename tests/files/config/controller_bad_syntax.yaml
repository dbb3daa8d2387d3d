# expect-key: line 6, column
# expect: invalid YAML
mass: 0.1
force_bound: 1.0
law: {alpha: 0.6
setpoint: 1
