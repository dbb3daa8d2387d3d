# expect-key: bus.options.channel
# expect: set bus.channel instead
mass: 0.1
force_bound: 1.0
bus:
  options: {channel: can1}
