"""Pydantic schema families, one module per resource (``…Create``, ``…Update``, ``…Public``).

Request models forbid extra fields; response models never carry secrets (hashes; tokens and
generated passwords appear once, in the response to their creation).
"""
