# expect-key: duration_s
# expect: must be > 0
name: x
duration_s: 0
