# expect-key: bus.bitrate
# expect: expected an integer
mass: 0.1
force_bound: 1.0
bus: {bitrate: 1M}
