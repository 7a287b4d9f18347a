"""Generated gRPC code for ``cp3er.env.v1`` (not committed; see ``cp3er_client._proto``)."""
