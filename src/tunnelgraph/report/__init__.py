"""The run report: figures and the self-contained HTML page with its Markdown summary
(`html.py`)."""
