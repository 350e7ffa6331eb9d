"""HTML trust report and reviewer archive, rendered from results.json only."""
