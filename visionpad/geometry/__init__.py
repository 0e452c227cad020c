"""Pure geometry functions (numpy for data preparation, torch for the model)."""
