"""The figures of ``eha-hil bench``."""
