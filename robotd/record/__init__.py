"""Recording the daemon's topics to MCAP (Foxglove's well-known schemas) and replaying sensor logs.

``schemas``  the JSON schemas and the message ⇄ JSON conversions, one place for both directions
``mcapio``   an MCAP writer that closes a chunk every second, and a reader that survives a crash
``recorder`` the service behind ``--record`` and ``/api/record``
``sources``  replay sources: robotd MCAP recordings and CARMEN logs, as one time-ordered stream
``live``     the Foxglove WebSocket server (extra ``foxglove``)
"""
