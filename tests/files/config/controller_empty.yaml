# expect-key: mass
# expect: required key is missing
# nothing here
