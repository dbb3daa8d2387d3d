# expect-key: watchdog.feedback_timeout_periods
# expect: must be >= 1
mass: 0.1
force_bound: 1.0
watchdog: {feedback_timeout_periods: 0.5}
