# expect-key: plant
# expect: expected a mapping
name: x
plant: [1, 2]
