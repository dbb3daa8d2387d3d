# expect-key: plant.perturbation.harmonic.omga
# expect: did you mean 'omega'
name: x
plant:
  perturbation:
    harmonic: {omga: 20}
