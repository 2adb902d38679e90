"""The mutation table of tests/mutants.py, one module per area of the code it mutates."""
