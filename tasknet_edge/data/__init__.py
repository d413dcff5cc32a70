"""Data in: the split types every recipe returns, and the readers and generators of each data set."""
