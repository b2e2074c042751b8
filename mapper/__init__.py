"""matmap mapper: geometry, Bayesian material voxel map, odometry, queries, persistence.

Depends on numpy and Open3D only: no torch, no gRPC (the service wraps it).
"""
