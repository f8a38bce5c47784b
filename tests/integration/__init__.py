"""Service tests against a real ``oscl serve`` process (STYLE 15)."""
