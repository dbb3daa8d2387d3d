# expect-key: realtime.timer_slack_ns
# expect: must be >= 1
mass: 0.1
force_bound: 1.0
realtime: {timer_slack_ns: 0}
