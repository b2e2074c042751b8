"""matmap: the generated gRPC contract (``matmap.v1``) and the package version."""
__version__ = "0.1.0"
