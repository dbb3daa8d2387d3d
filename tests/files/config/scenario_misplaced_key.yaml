# expect-key: controller.alpha
# expect: did you mean 'controller.law.alpha'
name: x
controller: {alpha: 0.3}
