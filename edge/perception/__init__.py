"""LiDAR perception: filtering, downsampling, clustering and per-cluster measurements."""
