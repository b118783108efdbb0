# yamllint settings for deploy/ and .github/ (scripts/lint-deploy).
extends: default
rules:
  line-length:
    max: 100
  document-start: disable
  truthy:
    check-keys: false
  comments:
    # cloud-init reads a file only if its first line is exactly "#cloud-config".
    ignore: deploy/cloud-init/
