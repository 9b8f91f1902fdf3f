"""Hostile use, by the module each case guards: a user's data is never lost, every bad input is
refused in one line, no traceback, no hang, memory bounded."""
