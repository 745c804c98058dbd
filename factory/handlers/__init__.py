"""The workers' handlers: simulate, render, train and register, each a thin handle(job, ctx) over the backends; capture labels one multi-view capture."""
