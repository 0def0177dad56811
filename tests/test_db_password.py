"""A server's password need not be on the command line, where `ps` shows it (issue 32)."""

from capa.core.config import db_url


def test_a_server_url_without_a_password_takes_capa_db_password(monkeypatch):
    monkeypatch.setenv("CAPA_DB_PASSWORD", "s3cr:t/")
    assert (
        db_url("postgresql+psycopg://capa@db.example/capa") == "postgresql+psycopg://capa:s3cr%3At%2F@db.example/capa"
    )
    # A password in the URL wins; SQLite has none to take.
    assert (
        db_url("postgresql+psycopg://capa:given@db.example/capa") == "postgresql+psycopg://capa:given@db.example/capa"
    )
    assert db_url("kb.db") == "sqlite:///kb.db"


def test_without_it_the_url_is_left_to_postgresql_s_own_password_file(monkeypatch):
    monkeypatch.delenv("CAPA_DB_PASSWORD", raising=False)
    assert db_url("postgresql+psycopg://capa@db.example/capa") == "postgresql+psycopg://capa@db.example/capa"


def test_kb_info_never_shows_the_password(cli, monkeypatch, pg_url):
    from sqlalchemy.engine import make_url

    monkeypatch.setenv("CAPA_DB_PASSWORD", "hunter2")
    url = make_url(pg_url).set(password=None).render_as_string(hide_password=False)
    shown = cli("--db", url, "kb", "info")
    assert shown.exit_code == 0, shown.output  # the test server trusts its socket: any password passes
    assert "hunter2" not in shown.output and "postgresql" in shown.output  # this KB, not the fixture's file
