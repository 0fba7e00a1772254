"""A user's own package: a policy and a task defined outside vfp-suite, used by the tests."""
