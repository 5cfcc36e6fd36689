"""Fusion strategies: each composes the perception blocks of edge.perception into one tick."""
