"""File formats and media: cameras, frame sources, output writers, Rerun recordings."""
