"""One module per file format. Every step reads and writes through these."""
