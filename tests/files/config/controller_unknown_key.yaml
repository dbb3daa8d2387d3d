# expect-key: law.alpah
# expect: did you mean 'alpha'
mass: 0.1
force_bound: 1.0
law:
  alpah: 0.6
