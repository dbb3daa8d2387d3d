# expect-key: perturbation.harmonic.omega
# expect: must be >= 0
mass: 0.1
force_bound: 1.0
perturbation:
  harmonic: {amplitude: 0.1, omega: -20}
