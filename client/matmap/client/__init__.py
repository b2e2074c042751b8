"""matmap.client: the Python client of the matmap v1 API (sync and asyncio).

    from matmap.client import MatmapClient, AsyncMatmapClient, MatmapError

Depends on numpy, grpcio, grpcio-health-checking, protobuf and googleapis-common-protos only (the `matmap-client`
distribution, ../client in the repository); the server depends on it, not the reverse.
"""
from matmap.client._common import RetryPolicy, Segmentation, TlsConfig, intrinsics_message, message_size_options
from matmap.client.aio import AsyncMatmapClient
from matmap.client.errors import MatmapError
from matmap.client.images import color_image, decode_labels, depth_image, image_file
from matmap.client.sync import MatmapClient
from matmap.v1 import SESSION_HEADER

__all__ = ["AsyncMatmapClient", "MatmapClient", "MatmapError", "RetryPolicy", "SESSION_HEADER", "Segmentation",
           "TlsConfig", "color_image", "decode_labels", "depth_image", "image_file", "intrinsics_message", "message_size_options"]
