# expect-key: perturbation.friction.coulomb
# expect: must be > 0
mass: 0.1
force_bound: 1.0
perturbation:
  friction: {coulomb: -0.5}
