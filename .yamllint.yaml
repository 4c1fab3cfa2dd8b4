# yamllint for deploy/ (tests/deploy runs it)
extends: default
rules:
  line-length:
    max: 100
  document-start: disable
  truthy:
    check-keys: false
  comments:
    min-spaces-from-content: 1
