"""File I/O at the edges: JSON-safe conversion, atomic writes, point clouds and the HTML report builder (`report_html`)."""
