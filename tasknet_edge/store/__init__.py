"""What is written to disk and read back: atomic artifacts with hashes, JSON records, trained runs."""
