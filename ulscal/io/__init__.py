"""File I/O at the edges: JSON-safe conversion and atomic writes (point clouds and images later)."""
