# expect-key: (top level)
# expect: expected a mapping
- mass: 0.1
