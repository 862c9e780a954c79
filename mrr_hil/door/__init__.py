"""The door task: estimation (eq. 3-8), planning, the base path, the opening's controllers, the sequence."""
