"""Where the CLI and the Python client find the server's URL and the user's token.

First found wins, separately for the URL and the token:

1. ``--url`` / ``--token`` on the command line (or arguments to ``from_config``);
2. the environment: ``TRIFINGER_URL``, ``TRIFINGER_TOKEN``;
3. the config file ``trifinger-submit login`` writes (mode 0600):
   ``$TRIFINGER_SUBMIT_CONFIG``, else ``$XDG_CONFIG_HOME/trifinger-submit/config.toml``,
   else ``~/.config/trifinger-submit/config.toml``::

       url = "https://cluster.example.org"
       token = "tfr_..."
"""

from __future__ import annotations

import json
import os
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

CONFIG_ENV = "TRIFINGER_SUBMIT_CONFIG"
URL_ENV = "TRIFINGER_URL"
TOKEN_ENV = "TRIFINGER_TOKEN"
LOGIN_HINT = "run `trifinger-submit login` (or set TRIFINGER_TOKEN, or pass --token)"


class ConfigError(Exception):
    """No URL, or an unreadable config file; the message says what to do."""


@dataclass(frozen=True)
class StoredConfig:
    url: str | None = None
    token: str | None = None


@dataclass(frozen=True)
class ClientConfig:
    url: str
    token: str | None
    #: where each came from, for messages: "--url", "TRIFINGER_URL", "config file ..."
    url_source: str
    token_source: str | None


def config_path() -> Path:
    override = os.environ.get(CONFIG_ENV)
    if override:
        return Path(override).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "trifinger-submit" / "config.toml"


def load_config(path: Path | None = None) -> StoredConfig:
    path = path or config_path()
    if not path.is_file():
        return StoredConfig()
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(
            f"cannot read {path}: {error}; fix or delete it and run `trifinger-submit login`"
        ) from None
    url, token = data.get("url"), data.get("token")
    return StoredConfig(
        url=url if isinstance(url, str) and url else None,
        token=token if isinstance(token, str) and token else None,
    )


def save_config(url: str, token: str, path: Path | None = None) -> Path:
    """Write the config file atomically, readable by its owner only (0600)."""
    path = path or config_path()
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    # JSON strings are valid TOML basic strings (same escapes).
    text = f"url = {json.dumps(url)}\ntoken = {json.dumps(token)}\n"
    fd, tmp_name = tempfile.mkstemp(prefix=".config.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    os.chmod(path, 0o600)
    return path


def resolve(url: str | None = None, token: str | None = None) -> ClientConfig:
    """The URL and token to use (see the module's doc). Raises :class:`ConfigError` when
    there is no URL; a missing token is left for the server to refuse (401)."""
    path = config_path()
    stored = load_config(path)
    found_url, url_source = url, "--url"
    if not found_url and os.environ.get(URL_ENV):
        found_url, url_source = os.environ[URL_ENV], URL_ENV
    if not found_url and stored.url:
        found_url, url_source = stored.url, f"config file {path}"
    if not found_url:
        raise ConfigError(
            f"no server URL: pass --url, set {URL_ENV}, or run "
            "`trifinger-submit login --url https://...`"
        )
    found_token: str | None = token
    token_source: str | None = "--token" if token else None
    if not found_token and os.environ.get(TOKEN_ENV):
        found_token, token_source = os.environ[TOKEN_ENV], TOKEN_ENV
    if not found_token and stored.token:
        found_token, token_source = stored.token, f"config file {path}"
    return ClientConfig(found_url.rstrip("/"), found_token, url_source, token_source)
