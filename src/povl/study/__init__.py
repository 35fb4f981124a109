"""The planning study (``povl plan``): its settings, the run over scenarios and forecasters, the result
store that makes it resumable, and its tables, report and figures."""
