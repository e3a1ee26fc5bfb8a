"""Behaviour-tree stages, placement subtrees and the tree factory."""
