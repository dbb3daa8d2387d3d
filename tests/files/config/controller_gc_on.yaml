# expect-key: realtime.gc
# expect: must be one of freeze, disable, off
mass: 0.1
force_bound: 1.0
realtime: {gc: on}
