"""The bus plumbing: zenoh helpers, peer streams, the inbox, control, identities and signatures,
process supervision."""
