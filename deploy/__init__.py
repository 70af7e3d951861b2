"""See the package docstring in echodrive/__init__.py."""
