"""The reference flight software: it sees the plant's measurements and its own models, never the
truth (a test reads the imports: nothing here imports ``gnc_client.truth``)."""
