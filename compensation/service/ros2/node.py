"""A ROS 2 node on a zenoh session as rmw_zenoh makes one: liveliness tokens for the node and each of
its publishers, subscriptions and services; the attachment on every sample; services as
queryables; and whether anyone subscribes to a topic (docs/ROS2.md).

Nothing here knows ronaf's messages: payloads are CDR bytes made by ``ros2.codec``.
"""

from __future__ import annotations

import hashlib
import itertools
import threading
import time
from collections.abc import Callable

import zenoh

from ronaf.compensation.service.loop import log
from ronaf.compensation.service.ros2.names import (
    SERVICE_TYPE,
    dds_type_name,
    decode_attachment,
    encode_attachment,
    liveliness_token,
    mangle,
    qualify,
    service_type_hash,
    topic_key,
    type_hash,
    typestore,
)


class Ros2Publisher:
    """A publisher of one topic: every put carries rmw_zenoh's attachment (sequence number from 1,
    the publish time in ns, this publisher's gid)."""

    def __init__(self, pub: zenoh.Publisher, key: str, topic: str, gid: bytes, token) -> None:
        self._pub, self.key, self.topic, self.gid, self._token = pub, key, topic, gid, token
        self._seq = itertools.count(1)

    def put(self, data: bytes) -> None:
        self._pub.put(data, attachment=encode_attachment(next(self._seq), time.time_ns(), self.gid))

    def undeclare(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


class Ros2Node:
    """The node ``namespace/name`` in ``domain_id`` on ``session``. Entities get ids in declaration
    order and gids from the session's zenoh id and their id (16 bytes, as rmw_zenoh's gids)."""

    def __init__(self, session: zenoh.Session, domain_id: int, name: str, namespace: str = "") -> None:
        self.session, self.domain_id, self.name = session, domain_id, name
        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        self.zid = str(session.info.zid())
        self._ids = itertools.count(1)
        self.node_id = 0
        self._entities: list = []
        self._lock = threading.Lock()
        self._token = session.liveliness().declare_token(
            liveliness_token(domain_id, self.zid, self.node_id, 0, "node", name, self.namespace))

    def qualified(self, topic: str) -> str:
        """``topic`` as a fully qualified name (relative names below the node's namespace)."""
        return qualify(topic, "" if self.namespace == "/" else self.namespace)

    def _declare(self, kind: str, topic: str, ros_type: str, hash_: str | None = None) -> tuple[bytes, object]:
        """A new entity's gid and liveliness token."""
        eid = next(self._ids)
        gid = hashlib.sha256(f"{self.zid}/{self.node_id}/{eid}".encode()).digest()[:16]
        token = self.session.liveliness().declare_token(liveliness_token(
            self.domain_id, self.zid, self.node_id, eid, kind, self.name, self.namespace, topic=topic,
            ros_type=ros_type, hash_=hash_))
        return gid, token

    def key(self, topic: str, ros_type: str) -> str:
        """The data key of ``topic`` (relative names below the node's namespace)."""
        return topic_key(self.domain_id, self.qualified(topic), ros_type)

    def publisher(self, topic: str, ros_type: str, **options) -> Ros2Publisher:
        topic = self.qualified(topic)
        key = topic_key(self.domain_id, topic, ros_type)
        gid, token = self._declare("publisher", topic, ros_type)
        return Ros2Publisher(self.session.declare_publisher(key, **options), key, topic, gid, token)

    def subscriber(self, topic: str, ros_type: str, handler):
        """A zenoh subscriber of the topic's data key (``handler``: a callback or a channel) and its
        liveliness token; both are undeclared by ``close``."""
        topic = self.qualified(topic)
        _, token = self._declare("subscription", topic, ros_type)
        sub = self.session.declare_subscriber(topic_key(self.domain_id, topic, ros_type), handler)
        self._entities.append(token)
        return sub

    def service(self, name: str, handler: Callable[[bytes, dict], tuple[bool, str]]):
        """A std_srvs/srv/Trigger server: ``handler(request CDR, requester)`` (the client's gid and
        sequence number from the attachment) returns (success, message), sent
        back as the Trigger response with the request's sequence number and the client's gid."""
        name = self.qualified(name)
        h = service_type_hash()
        _, token = self._declare("service", name, SERVICE_TYPE, hash_=h)
        key = f"{self.domain_id}/{name[1:]}/{dds_type_name(SERVICE_TYPE)}/{h}"
        store = typestore()
        response_type = store.types[SERVICE_TYPE + "_Response"]

        def on_query(query: zenoh.Query) -> None:
            seq, client_gid = 0, bytes(16)
            try:
                if query.attachment is not None:
                    seq, _, client_gid = decode_attachment(query.attachment.to_bytes())
                request = query.payload.to_bytes() if query.payload is not None else b""
                store.deserialize_cdr(request, SERVICE_TYPE + "_Request")
                ok, text = handler(request, {"ros2_gid": client_gid.hex(), "sequence_number": seq})
            except Exception as e:  # noqa: BLE001 - a bad request gets a refusal, never an exception in zenoh's thread
                log.warning("service %s: bad request (%s)", name, str(e))
                ok, text = False, f"bad request: {e}"
            payload = bytes(store.serialize_cdr(response_type(success=bool(ok), message=str(text)), SERVICE_TYPE + "_Response"))
            query.reply(query.key_expr, payload, attachment=encode_attachment(seq, time.time_ns(), client_gid))
            query.drop()  # final: nothing that still refers to it may hold the client waiting

        self._entities.append(token)
        return self.session.declare_queryable(key, on_query, complete=True)

    def subscribers_of(self, topic: str, ros_type: str, timeout: float = 1.0) -> list[str]:
        """The subscription tokens on ``topic`` of ``ros_type`` in the graph now (any node)."""
        topic = self.qualified(topic)
        pattern = f"@ros2_lv/{self.domain_id}/*/*/*/MS/*/*/*/{mangle(topic)}/{dds_type_name(ros_type)}/{type_hash(ros_type)}/*"
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(pattern, timeout=timeout) if r.ok is not None]

    def watch_subscribers(self, topic: str, ros_type: str, on_change: Callable[[int], None]):
        """Call ``on_change(count)`` whenever a subscription of ``topic`` appears or goes (the
        liveliness subscriber is returned; undeclare it to stop)."""
        topic = self.qualified(topic)
        pattern = f"@ros2_lv/{self.domain_id}/*/*/*/MS/*/*/*/{mangle(topic)}/{dds_type_name(ros_type)}/{type_hash(ros_type)}/*"
        alive: set[str] = set()

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    alive.add(k)
                else:
                    alive.discard(k)
                n = len(alive)
            on_change(n)

        return self.session.liveliness().declare_subscriber(pattern, on_sample, history=True)

    def close(self) -> None:
        for token in self._entities:
            token.undeclare()
        self._entities.clear()
        self._token.undeclare()



def call_trigger(session: zenoh.Session, domain_id: int, service: str, namespace: str = "",
                 timeout: float = 5.0) -> tuple[bool, str]:
    """Call an std_srvs/srv/Trigger service as an rmw_zenoh client does (a query on the service's
    key with the request's CDR and the attachment); (success, message), or (False, why) when no
    server answered or the answer does not decode."""
    import os

    from ronaf.compensation.service.ros2.codec import decode_trigger_response, encode_trigger_request

    name = qualify(service, namespace)
    k = f"{domain_id}/{name[1:]}/{dds_type_name(SERVICE_TYPE)}/{service_type_hash()}"
    attachment = encode_attachment(1, time.time_ns(), os.urandom(16))
    replies = list(session.get(k, payload=encode_trigger_request(), attachment=attachment, timeout=timeout))
    if not replies:
        return False, f"no server of {name} answered within {timeout:g} s"
    r = replies[0]
    if r.ok is None:
        return False, f"{name} replied with an error: {r.err.payload.to_bytes()[:200]!r}"
    try:
        return decode_trigger_response(r.ok.payload.to_bytes())
    except Exception as e:  # noqa: BLE001
        return False, f"{name}: {e}"
