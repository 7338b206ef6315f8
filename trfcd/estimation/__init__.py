"""The functional core: plain numpy/scipy with explicit state. No I/O, no clocks, no asyncio."""
