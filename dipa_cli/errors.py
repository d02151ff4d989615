"""dipa's error types. The CLI turns every ``DipaError`` into one line on stderr and exit 2."""


class DipaError(Exception):
    """A user-facing error: bad input, a refused operation, a dataset that is not valid."""


class DatasetError(DipaError):
    """The dataset is missing, malformed, or the request does not fit it."""


class DatasetLockedError(DatasetError):
    """Another process is writing to the dataset."""
