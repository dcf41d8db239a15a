"""Helpers shared by test modules: data makers and small configs.

Test modules import these from here, never from one another or from a conftest: a
helper then has one home, and a test module can be moved or deleted without breaking
others."""
