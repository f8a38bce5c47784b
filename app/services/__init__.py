"""Services: the single writer (engine), feature extraction and the push notifier."""
