# expect-key: name
# expect: must not be empty
name: ""
