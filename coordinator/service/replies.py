"""Answering a worker's query: a message, a refusal, a hello reply with its proof; each query once.

Both the Zenoh callbacks (``intake``) and the dispatcher answer queries; a reply that
cannot be sent (its querier gone) is counted, never raised.  A query the coordinator
refuses gets an error reply encoded ``ERROR_ENCODING`` (``protocol.messages``), so that a
worker can tell it from Zenoh's own timeout reply.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import zenoh

from coordinator.service.tally import Tally
from protocol.credentials import reply_proof
from protocol.messages import ERROR_ENCODING, Hello, HelloReply, Message, ProtocolError, decode, encode
from protocol.transport import zenoh_text

_ERROR_ENCODING = zenoh.Encoding(ERROR_ENCODING)


def send(query: zenoh.Query, message: Message, tally: Tally) -> None:
    try:
        query.reply(query.key_expr, encode(message))
    except zenoh.ZError as error:
        tally.count("reply_failures", zenoh_text(error), level=logging.INFO)
    finally:
        query.drop()


def send_error(query: zenoh.Query, text: str, tally: Tally) -> None:
    try:
        query.reply_err(text.encode(), encoding=_ERROR_ENCODING)
    except zenoh.ZError as error:
        tally.count("reply_failures", zenoh_text(error), level=logging.INFO)
    finally:
        query.drop()


def refuse(query: zenoh.Query, kind: str, error: Exception, tally: Tally) -> None:
    """A query whose content is wrong: counted as ``rejected_<kind>`` and answered with the error."""
    tally.count(f"rejected_{kind}", str(error))
    send_error(query, str(error), tally)


def send_hello_reply(
    query: zenoh.Query, hello: Hello, reply: HelloReply, secret: str | None, tally: Tally
) -> None:
    """A hello's answer, proving (on a run with a secret) that it comes from this run's coordinator."""
    if secret is not None:
        reply = replace(reply, proof=reply_proof(secret, *reply.proof_fields(hello.nonce)))
    send(query, reply, tally)


def decoded(data: zenoh.ZBytes | None, what: str, expected: type, limit: int):
    """A message from a query's payload or attachment: present, not too large, valid."""
    if data is None:
        raise ProtocolError(f"{what}: missing")
    if len(data) > limit:
        raise ProtocolError(f"{what}: {len(data)} bytes, more than the {limit} allowed")
    return decode(data.to_bytes(), expected)
