"""Keep API keys out of the logs.

Browsers pass the key as ``?access_token=`` to the event endpoints, and uvicorn writes the
request line, query string included, to its access log (and a websocket's to
``uvicorn.error``). ``RedactQueryTokens`` rewrites the value of every query parameter whose
name contains ``token`` or ``key`` (any case) to ``[redacted]`` before a record is emitted.
"""

from __future__ import annotations

import logging
import re

REDACTED = "[redacted]"
# a query parameter (after ? or &) named like *token* or *key*, up to the next separator
_QUERY_TOKEN = re.compile(r"([?&][^=&#\s\"']*(?:token|key)[^=&#\s\"']*=)[^&#\s\"']*", re.I)
# uvicorn's request loggers; logger filters (unlike handlers) survive the dictConfig that
# uvicorn applies at start-up
UVICORN_LOGGERS = ("uvicorn.access", "uvicorn.error")
PACKAGE = __name__.split(".")[0]


def redact_query_tokens(text: str) -> str:
    return _QUERY_TOKEN.sub(rf"\g<1>{REDACTED}", text)


class RedactQueryTokens(logging.Filter):
    """Redacts query tokens in the message and its string arguments (uvicorn's access
    formatter reads the arguments one by one, so they stay a tuple)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact_query_tokens(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(
                redact_query_tokens(a) if isinstance(a, str) else a for a in record.args
            )
        elif isinstance(record.args, dict):
            record.args = {
                k: redact_query_tokens(v) if isinstance(v, str) else v
                for k, v in record.args.items()
            }
        return True


def install_log_redaction() -> None:
    """Add the filter, once, to uvicorn's request loggers and to every logger of this
    package (a logger's filters see only its own records, not its children's; our
    modules make their loggers when they are imported)."""
    ours = [n for n in logging.root.manager.loggerDict if n.split(".")[0] == PACKAGE]
    for name in [*UVICORN_LOGGERS, *ours]:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactQueryTokens) for f in logger.filters):
            logger.addFilter(RedactQueryTokens())
