"""Generated from protos/matmap/v1/*.proto by `make protos` (python -m service.protogen)."""
