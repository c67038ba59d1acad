"""The study's stored protocols, parsed once per hash for the pages that need them.

A participant's questionnaires and its modes' labels come from the protocol
it runs under (`study.runtime.session.current_protocol_hash`), read from the
``protocols`` table's ``toml_text`` with `parse_protocol_text`, as a
resumed session reads its file. The text is parsed once per hash; its hash
must come out as stored (else this installation reads the protocol
otherwise than the one that stored it, and nothing is answered under it).
"""

from __future__ import annotations

import threading

from sqlalchemy import Engine, select

from study.config.protocol import ProtocolFile, parse_protocol_text
from study.errors import ProtocolError, StorageError
from study.record.schema import ProtocolRecord


class Protocols:
    """The protocols of one study database, each parsed at its first use (module docstring)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._parsed: dict[str, ProtocolFile] = {}
        self._lock = threading.Lock()

    def get(self, protocol_hash: str) -> ProtocolFile:
        """The protocol stored under ``protocol_hash``; `StorageError` if it cannot be read."""
        with self._lock:
            found = self._parsed.get(protocol_hash)
        if found is not None:
            return found
        table = ProtocolRecord.__table__
        with self.engine.connect() as conn:
            row = conn.execute(
                select(table.c.toml_text, table.c.source_path).where(table.c.hash == protocol_hash)
            ).first()
        if row is None:
            raise StorageError(f"protocol {protocol_hash[:12]} is not in the database")
        try:
            pf = parse_protocol_text(
                row.toml_text, row.source_path, f"protocol {protocol_hash[:12]}"
            )
        except ProtocolError as e:
            raise StorageError(f"the stored protocol cannot be read here: {e}") from None
        if pf.hash != protocol_hash:
            raise StorageError(
                f"protocol {protocol_hash[:12]} reads as hash {pf.short_hash} with this version of"
                " ngsc-study; serve the study with the version that ran it"
            )
        with self._lock:
            self._parsed[protocol_hash] = pf
        return pf
