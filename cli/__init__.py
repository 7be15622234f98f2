"""Command-line interface: one thin click command per stage."""
