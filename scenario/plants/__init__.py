"""Built-in plant profiles (package data) for `trailerflock run --plant NAME`."""
