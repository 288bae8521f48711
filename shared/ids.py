"""The identifier rule: what a site, sensor, spot, zone, panel, vehicle or gateway id may be.

An identifier is 1 to 64 ASCII characters from ``A-Z a-z 0-9 _ . : -``, the first a letter
or a digit. The character set excludes the Zenoh metacharacters ``/ * $ # ?`` (an id can
never widen a key into a wildcard or split it into two chunks, see ``shared.keys``); the
first character keeps ids apart from option-like and hidden names.

Pure: used by the contracts, the key space, the gateway's checks and the API's paths.
"""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import Field

__all__ = [
    "IDENTIFIER_PATTERN",
    "ID_CHARS",
    "ID_MAX_LENGTH",
    "SITE_ID_PATTERN",
    "Identifier",
    "is_identifier",
]

ID_CHARS = "A-Za-z0-9_.:-"  # a regex character class body
ID_MAX_LENGTH = 64
IDENTIFIER_PATTERN = rf"^[A-Za-z0-9][{ID_CHARS}]*$"  # with a length of 1 to ID_MAX_LENGTH

# a site id is an identifier without ":": it stands inside NGSI-LD ids
# (urn:ngsi-ld:<Type>:<site>:<item>), which are split on ":"
SITE_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"

_IDENTIFIER = re.compile(IDENTIFIER_PATTERN)

Identifier = Annotated[
    str, Field(min_length=1, max_length=ID_MAX_LENGTH, pattern=IDENTIFIER_PATTERN)
]


def is_identifier(value: object) -> bool:
    """Whether ``value`` is an identifier."""
    return (
        isinstance(value, str)
        and len(value) <= ID_MAX_LENGTH
        and _IDENTIFIER.fullmatch(value) is not None
    )
