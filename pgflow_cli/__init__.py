"""pgflow: 3D PGFlow potential-flow guidance for drone swarms."""

__version__ = "0.1.0"
