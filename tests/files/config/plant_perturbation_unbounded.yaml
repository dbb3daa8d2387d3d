# expect-key: perturbation
# expect: allow_unbounded_perturbation
mass: 0.1
force_bound: 1.0
perturbation:
  friction: {coulomb: 0.5}
  harmonic: {amplitude: 0.6, omega: 20}
