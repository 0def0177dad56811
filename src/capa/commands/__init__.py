"""Typer commands: parse options, call one service function, print. No logic of their own."""
