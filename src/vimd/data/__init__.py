"""Datasets, LightningDataModules and dataset preparation."""
