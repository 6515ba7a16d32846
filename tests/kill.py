"""A simulated kill for the tools' ``on_event`` hooks."""


class Kill(Exception):
    """Raised from an ``on_event`` hook: the job stops there as if killed."""


def kill_after(n: int):
    """An ``on_event`` hook that raises :class:`Kill` at the ``n``-th event."""
    seen = []

    def hook(kind, info):
        seen.append(info)
        if len(seen) == n:
            raise Kill

    return hook
