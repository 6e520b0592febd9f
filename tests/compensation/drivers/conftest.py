"""The drivers' tests share the service tests' plans of the test disc."""

from tests.compensation.service.conftest import plans  # noqa: F401 (the fixture)


def stop_igtl(node, timeout: float = 5.0) -> bool:
    """Stop a pyigtl client or server within ``timeout`` s, whatever state its socket is in: its own
    ``stop`` (which waits for its thread without a limit) runs on a daemon thread; if that has not
    returned in time, the thread is asked to end and its sockets are closed under it. True when it
    stopped by itself."""
    import threading

    t = threading.Thread(target=node.stop, daemon=True)
    t.start()
    t.join(timeout)
    if not t.is_alive():
        return True
    node.communication_thread_stop_requested = True
    for name in ("socket", "server_socket", "client_socket"):
        s = getattr(node, name, None)
        if s is not None:
            try:
                s.close()
            except OSError:
                pass
    t.join(timeout)
    return False
