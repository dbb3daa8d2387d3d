# expect-key: watchdog.reject_max
# expect: 1..20
mass: 0.1
force_bound: 1.0
watchdog: {reject_window: 20, reject_max: 21}
