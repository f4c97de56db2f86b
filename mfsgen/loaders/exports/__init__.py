"""Export formats: the interface (base.py), one module per layout, the registry."""
