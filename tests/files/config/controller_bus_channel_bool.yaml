# expect-key: bus.channel
# expect: expected a string or an integer
mass: 0.1
force_bound: 1.0
bus: {channel: true}
