"""The test suite, a package by layer (docs/architecture.md, "Tests"): its subpackages mirror
what they test, so two layers may each have a test module of the same name."""
