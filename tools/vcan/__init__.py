"""Run the ``vcan``-marked tests on a real Linux SocketCAN stack.

``python -m tools.vcan.run_suite [pytest args...]`` runs ``pytest -m vcan tests/vcan``
natively when ``vcan0`` is up, otherwise inside a throw-away QEMU (TCG) guest that
boots Debian's stock kernel with the host's root filesystem shared read-only over 9p.
"""
