# expect-key: line 5, column
# expect: invalid YAML
mass: 0.1
force_bound: 1.0
law: !!python/object:os.system {}
