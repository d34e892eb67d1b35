"""The LiDAR processing unit (docs/design.md §1, issue 4): Kalman smoothing, scan → world points,
the novelty filter (Algorithm 1), reward and observation maps, outlier removal, the map store.

Imports nothing heavy here: ``aerotwin.core.exploration`` and friends are imported directly.
"""
