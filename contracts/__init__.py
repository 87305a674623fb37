"""What services and workers share, and nothing else: settings, schemas, storage and
queue adapters. Neither side imports the other; both import this."""
