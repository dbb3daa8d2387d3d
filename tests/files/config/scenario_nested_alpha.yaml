# expect-key: controller.law.alpha
# expect: must be > 0
name: x
controller:
  law: {alpha: -0.6}
