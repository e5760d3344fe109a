"""Serving the planner to robots: the protocol-agnostic policy core (``policy``), the safety filter
(``safety``), the msgpack-numpy codec (``codec``), the openpi websocket server (``openpi_server``) and
the VLAgents adapter (``vlagents_adapter``, optional extra). ``duet serve`` is in ``cli``.
"""
