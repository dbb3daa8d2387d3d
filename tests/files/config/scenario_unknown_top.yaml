# expect-key: contoller
# expect: did you mean 'controller'
name: x
contoller: {}
