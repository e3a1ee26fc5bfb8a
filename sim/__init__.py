"""Simulated cell: world, pellets, stations, lighting and ground truth."""
