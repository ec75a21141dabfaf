"""The car: onboard runtime and the contracts shared with hil and training."""
