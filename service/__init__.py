"""The sdp-service HTTP service: registry database, REST API, serving and dashboard."""
