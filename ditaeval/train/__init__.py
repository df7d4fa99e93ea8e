"""``ditaeval train``: batched synchronous A3C (A2C) for MJOLNIR-o, and DITA's judge."""
