"""What a run leaves for people to look at: MCAP recordings, the live Foxglove server, figures."""
