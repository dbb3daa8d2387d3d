# Reference example of the paper: m = 0.1, U = 1, start (-1, 0), set point at the origin,
# 1 kHz, forward Euler. Time-optimal settling time from (-1, 0): 2*sqrt(m*|x1|/U) = 0.632 s.
name: friction
description: OTSM (alpha = 0.6) against Coulomb friction with Dahl presliding, Fc = 0.5
duration_s: 2.0

controller:
  axis: {node_id: 0}
  mass: 0.1              # model mass m
  force_bound: 1.0       # control bound U
  law: {kind: otsm, alpha: 0.6}
  setpoint: {position: 0.0, velocity: 0.0}
  period_us: 1000        # 1 kHz

plant:
  axis: {node_id: 0}
  mass: 0.1
  force_bound: 1.0
  initial: {position: -1.0, velocity: 0.0}
  integrator: euler      # the paper's first-order Euler solver
  period_us: 1000
  seed: 0
  perturbation:
    friction:
      model: dahl
      coulomb: 0.5       # Fc = 0.5 U
      stiffness: 1.0e4   # presliding length Fc/sigma = 5e-5, of the order of the ~1e-5 limit cycle
