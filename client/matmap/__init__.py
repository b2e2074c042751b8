"""matmap: the one version string of both distributions (matmap-client owns this file and
matmap.v1, the generated contract; the server distribution adds matmap.service and the rest)."""
__version__ = "0.1.0"
