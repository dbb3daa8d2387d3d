# expect-key: integrator
# expect: must be one of zoh, euler
mass: 0.1
force_bound: 1.0
integrator: rk4
