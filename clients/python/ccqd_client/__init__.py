"""ccqd-client: the ccqd protocol (``schemas/PROTOCOL.md``) in Python.

* :mod:`ccqd_client.protocol`: messages, arrays, envelopes, keys.
* :func:`open_session`, :class:`EnvClient`, :class:`PolicyClient`,
  :func:`discover`: blocking clients over zenoh.
* :class:`RemoteVectorEnv`, :class:`RemoteEnv`: a served env as a
  Gymnasium vector env or single env.
* :func:`serve`: your own Gymnasium environment as an env server the Rust
  optimizer trains against unchanged.
"""

from .net import EnvClient, PolicyClient, discover, mlp_forward, open_session
from .protocol import PROTOCOL_VERSION, ProtocolError, RemoteError, RequestTooLarge
from .server import EnvServer, serve
from .vector_env import RemoteEnv, RemoteVectorEnv

__all__ = [
    "PROTOCOL_VERSION",
    "EnvClient",
    "EnvServer",
    "PolicyClient",
    "ProtocolError",
    "RemoteEnv",
    "RemoteError",
    "RemoteVectorEnv",
    "RequestTooLarge",
    "discover",
    "mlp_forward",
    "open_session",
    "serve",
]
