"""What the migrations share: the id type and the key of the items of a site.

Written here, not taken from ``services.parking.models``: a migration must create the
schema it was written for, whatever the models become.
"""

from __future__ import annotations

import sqlalchemy as sa

__all__ = ["ID", "site_item_key"]

ID = sa.String(64)


def site_item_key() -> tuple[sa.Column[str], sa.Column[str]]:
    """The primary key of an item of a site: the site (its items go with it), then the id."""
    return (
        sa.Column("site_id", ID, sa.ForeignKey("site.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("id", ID, primary_key=True),
    )
