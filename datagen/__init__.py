"""Synthetic data sets on disk in the BOP format (writer, reader, generation, inspection)."""
