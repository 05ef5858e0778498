"""The process exit codes of every command, from BSD's sysexits.h (one definition; imports nothing)."""

EX_OK = 0
EX_USAGE = 64  # a bad command-line argument
EX_DATAERR = 65  # the input's data is bad (a log without CAN frames, a truth file without columns)
EX_NOINPUT = 66  # an input file is missing or unreadable
EX_UNAVAILABLE = 69  # a service or optional helper is not there (a bus driver, an extra)
EX_SOFTWARE = 70  # an internal error (a bug: the one line says so)
EX_CANTCREAT = 73  # an output file cannot be created
EX_IOERR = 74  # reading or writing failed midway
EX_CONFIG = 78  # the configuration is refused (file, key and reason)
