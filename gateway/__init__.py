"""The gateway: the only door for field data. Validates, de-duplicates, refuses with a reason."""
