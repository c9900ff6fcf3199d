"""The learner: networks, confidence, exploration, epochs, store, metrics, reports, CLI."""
