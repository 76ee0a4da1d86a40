"""The embedded broker: kombu's server-less filesystem transport, with each message written whole.

kombu's own `Channel._put` creates the message file under its final name and then writes into it,
while `_get` moves and reads whatever file it lists, without the lock: a consumer that lists the
folder in between reads an empty message, and the worker dies on the JSON error. It happened in a
CI run with training beside it (tests/e2e/test_continual_chain.py, embedded registry). Here a
message is written under a name the consumer skips (`_get` takes only `<name>.<queue>.msg`) and then
renamed to its final name, which is atomic on one filesystem: a listing sees a whole message or
none. `register()` makes `filesystem://` resolve to this transport in the process (the API, which
produces, and the worker, which consumes, both call it through service.settings.broker_settings).
"""

from __future__ import annotations

import os
import uuid
from time import monotonic
from typing import Any

from kombu.exceptions import ChannelError
from kombu.transport import TRANSPORT_ALIASES, filesystem
from kombu.utils.encoding import str_to_bytes
from kombu.utils.json import dumps


class Channel(filesystem.Channel):
    def _put(self, queue: Any, payload: Any, **kwargs: Any) -> None:  # type: ignore[override]
        """Put `payload` onto `queue`: written to a part file, then renamed into the queue."""
        name = f"{round(monotonic() * 1000)}_{uuid.uuid4()}.{queue}.msg"
        final = os.path.join(self.data_folder_out, name)
        part = os.path.join(self.data_folder_out, f"~{name}.part")  # not `<x>.<queue>.msg`: skipped
        try:
            with open(part, "wb") as f:
                f.write(str_to_bytes(dumps(payload)))
            os.replace(part, final)
        except OSError as exc:
            raise ChannelError(f"Cannot add file {final!r} to directory") from exc


class Transport(filesystem.Transport):
    Channel = Channel


def register() -> None:
    """Make `filesystem://` URLs use this transport in this process."""
    TRANSPORT_ALIASES["filesystem"] = f"{__name__}:Transport"
