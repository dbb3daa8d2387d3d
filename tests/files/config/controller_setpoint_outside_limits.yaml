# expect-key: setpoint.position
# expect: above limits.position_max
mass: 0.1
force_bound: 1.0
setpoint: {position: 2.0}
limits: {position_min: -1.5, position_max: 1.5}
