"""The version of this software (ocfactory and oclearn): the one place it is written."""

__version__ = "0.1.0"
