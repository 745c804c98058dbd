"""The dataset store: MCAP shards (layout, writer, reader, index, raw records), the channels written to them, and dataset access."""
