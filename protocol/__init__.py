"""The wire of mvd-cluster: key expressions, versioned messages, codec and transports.

No torch and no `mvd` import here: camera names and the like come in as parameters.

    from protocol import encode, decode, keys, ZenohTransport, ZenohSettings, TransitionChunk
"""

from protocol import keys, messages
from protocol.codec import CODECS, Codec, DecodeError, Limits, decode, encode, message_type
from protocol.messages import (
    SCHEMA_VERSION,
    ActReply,
    ActRequest,
    EvalResult,
    Heartbeat,
    Message,
    Progress,
    RunInfo,
    TransitionChunk,
    Weights,
    weights_checksum,
)
from protocol.receive import ReceiveCounters, receive
from protocol.transport import (
    Congestion,
    Handle,
    InProcessBus,
    InProcessTransport,
    Sample,
    Subscription,
    Transport,
)
from protocol.zenoh_transport import ZenohSettings, ZenohTransport, zenoh_config

__all__ = [
    "CODECS",
    "SCHEMA_VERSION",
    "ActReply",
    "ActRequest",
    "Codec",
    "Congestion",
    "DecodeError",
    "EvalResult",
    "Handle",
    "Heartbeat",
    "InProcessBus",
    "InProcessTransport",
    "Limits",
    "Message",
    "Progress",
    "ReceiveCounters",
    "RunInfo",
    "Sample",
    "Subscription",
    "TransitionChunk",
    "Transport",
    "Weights",
    "ZenohSettings",
    "ZenohTransport",
    "decode",
    "encode",
    "keys",
    "message_type",
    "messages",
    "receive",
    "weights_checksum",
    "zenoh_config",
]
