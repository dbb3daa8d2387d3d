# expect-key: perturbation.harmonic.omga
# expect: did you mean 'omega'
mass: 0.1
force_bound: 1.0
perturbation:
  harmonic: {amplitude: 0.1, omga: 20}
