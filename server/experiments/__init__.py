"""The paper protocol as a background job: progress, tables and figure."""
