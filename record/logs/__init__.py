"""The SCPS log format: schema, writer, readers, the road view, palette, verification, digests."""
