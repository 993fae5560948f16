"""Which repository URLs and refs a job may name — checked before any git process runs.

Standard library only: the server imports this at submit time to answer 422 with the
reason, and the worker checks again right before fetching (it never trusts the queue).

The rules follow how git itself reads a URL, so that what we check is what git would
connect to:

- ``<transport>::<address>`` (``ext::sh -c ...`` runs a command) is always refused.
- ``scheme://...``: only ``https`` to an allowed host (port 443 at most); ``ssh://`` only
  when the policy allows ssh; ``file://`` only when it allows local repositories; ``http``,
  ``git`` and every other scheme are refused (no transport security / not needed).
- no scheme, and a ``:`` before the first ``/``: git reads ``[user@]host:path`` as ssh
  (scp-like); otherwise it is a local path. Local paths are returned as absolute
  ``file://`` URLs so that git cannot read them any other way.

The returned URL is the one to hand to git; never pass the user's original string.
"""

from __future__ import annotations

import os
import re
import unicodedata
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import SplitResult, unquote, urlsplit

__all__ = [
    "RepositoryPolicy",
    "RepositoryUrlError",
    "check_ref",
    "check_repository_url",
    "is_full_sha",
    "is_short_sha",
]


@dataclass(frozen=True)
class RepositoryPolicy:
    """Where jobs may fetch from. Production: the defaults (https to github.com only)."""

    allowed_hosts: tuple[str, ...] = ("github.com",)
    #: ``file://`` URLs and local paths: for development and tests only.
    allow_local: bool = False
    #: ``ssh://`` and ``user@host:path``, still only to ``allowed_hosts``.
    allow_ssh: bool = False


class RepositoryUrlError(ValueError):
    """A URL or ref the policy refuses; ``reason`` is a short stable code for the API
    ("bad_url", "bad_ref", "scheme_not_allowed", "host_not_allowed", "local_not_allowed",
    "ssh_not_allowed"), the message says what to change."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# git's own test for "<transport>::<address>" (transport.c: is_urlschemechar): a scheme-ish
# word directly followed by "::". Anything of that form goes to git-remote-<transport>.
_TRANSPORT_PREFIX = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*::")
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
_SSH_SCHEMES = frozenset({"ssh", "git+ssh", "ssh+git"})
_HEX = re.compile(r"^[0-9a-fA-F]+$")
# A host name as it may appear in allowed_hosts and in a URL: letters, digits, dots and
# dashes (IDNs must be given in their xn-- form, so that look-alikes never compare equal).
_HOSTNAME = re.compile(r"^[a-z0-9]([a-z0-9-]*[a-z0-9])?(\.[a-z0-9]([a-z0-9-]*[a-z0-9])?)*$")
_MAX_URL_LENGTH = 2048
_MAX_REF_LENGTH = 255


def _refuse_bad_characters(url: str) -> None:
    if not url or not url.strip():
        raise RepositoryUrlError("bad_url", "the repository URL is empty")
    if len(url) > _MAX_URL_LENGTH:
        raise RepositoryUrlError(
            "bad_url", f"the repository URL is longer than {_MAX_URL_LENGTH} characters"
        )
    if url.startswith("-"):
        # git would read "--upload-pack=..." as an option, not as a URL.
        raise RepositoryUrlError(
            "bad_url", "the repository URL starts with '-'; give an https:// URL"
        )
    for ch in url:
        # Category C* = control/format/unassigned: newlines would smuggle extra lines into
        # git's config or credential protocol; zero-width characters hide what the URL is.
        if ch.isspace() or unicodedata.category(ch).startswith("C"):
            raise RepositoryUrlError(
                "bad_url",
                "the repository URL contains whitespace or control characters; "
                "paste it again without spaces or line breaks (escape spaces as %20)",
            )
    if "\\" in url:
        # Python and git/curl disagree about backslashes in the authority part.
        raise RepositoryUrlError("bad_url", "the repository URL contains a backslash")


def _allowed(policy: RepositoryPolicy) -> frozenset[str]:
    return frozenset(h.strip().lower() for h in policy.allowed_hosts)


def _allowed_list(policy: RepositoryPolicy) -> str:
    return ", ".join(policy.allowed_hosts) if policy.allowed_hosts else "(none)"


def _check_host(host: str, policy: RepositoryPolicy) -> str:
    host = host.lower()
    if not _HOSTNAME.match(host):
        raise RepositoryUrlError("bad_url", f"'{host}' is not a valid host name")
    if host not in _allowed(policy):
        raise RepositoryUrlError(
            "host_not_allowed",
            f"host {host} is not allowed; allowed hosts: {_allowed_list(policy)}",
        )
    return host


def _refuse_credentials(parts: SplitResult, allow_user: bool) -> None:
    """Refuse a password/token in the URL without repeating it in the message (messages
    end up in API answers and logs)."""
    if "@" not in parts.netloc:
        return
    if parts.password is not None or not allow_user:
        raise RepositoryUrlError(
            "bad_url",
            "the repository URL contains credentials (user name or token before '@'); "
            "remove them: the repository must be public, and a token in a URL leaks into "
            "logs — revoke that token if it was real",
        )


def _split(url: str) -> SplitResult:
    try:
        parts = urlsplit(url)
        _ = parts.port  # raises ValueError for a port that is not a number 0-65535
    except ValueError as err:
        raise RepositoryUrlError("bad_url", f"the repository URL cannot be parsed: {err}") from err
    return parts


def _check_https(url: str, policy: RepositoryPolicy) -> str:
    parts = _split(url)
    _refuse_credentials(parts, allow_user=False)
    if parts.query or parts.fragment or url.endswith(("?", "#")):
        raise RepositoryUrlError(
            "bad_url", "the repository URL has a '?' or '#' part; give the plain clone URL"
        )
    if not parts.hostname:
        raise RepositoryUrlError("bad_url", "the repository URL has no host")
    host = _check_host(parts.hostname, policy)
    if parts.port not in (None, 443):
        raise RepositoryUrlError(
            "host_not_allowed",
            f"port {parts.port} is not allowed; use https://{host}/... without a port",
        )
    if parts.path.strip("/") == "":
        raise RepositoryUrlError(
            "bad_url", f"the URL names no repository; give https://{host}/OWNER/REPO"
        )
    # The default port is dropped and the host lower-cased, so one repository has one URL.
    return f"https://{host}{parts.path}"


def _check_ssh_url(url: str, policy: RepositoryPolicy) -> str:
    if not policy.allow_ssh:
        raise RepositoryUrlError(
            "ssh_not_allowed",
            "ssh URLs are not allowed; give the https:// URL of the repository",
        )
    parts = _split(url)
    _refuse_credentials(parts, allow_user=True)
    if parts.query or parts.fragment:
        raise RepositoryUrlError("bad_url", "the repository URL has a '?' or '#' part")
    if not parts.hostname:
        raise RepositoryUrlError("bad_url", "the repository URL has no host")
    host = _check_host(parts.hostname, policy)
    if parts.port not in (None, 22):
        raise RepositoryUrlError("host_not_allowed", f"ssh port {parts.port} is not allowed")
    if parts.path.strip("/") == "":
        raise RepositoryUrlError("bad_url", "the URL names no repository")
    user = f"{parts.username}@" if parts.username else ""
    _refuse_option_like(parts.username or "")
    return f"ssh://{user}{host}{parts.path}"


def _refuse_option_like(word: str) -> None:
    # ssh would read a user or host starting with '-' as an option (CVE-2017-1000117).
    if word.startswith("-"):
        raise RepositoryUrlError("bad_url", "the repository URL has a part starting with '-'")


def _check_scp_like(url: str, policy: RepositoryPolicy) -> str:
    if not policy.allow_ssh:
        raise RepositoryUrlError(
            "ssh_not_allowed",
            f"'{url}' is an ssh address, and ssh is not allowed; "
            "give the https:// URL of the repository (for example https://github.com/OWNER/REPO)",
        )
    userhost, _, path = url.partition(":")
    user, at, host = userhost.rpartition("@")
    if at and (not user or ":" in user):
        raise RepositoryUrlError("bad_url", "the ssh address has an empty or odd user name")
    _refuse_option_like(user)
    _refuse_option_like(host)
    host = _check_host(host, policy)
    if not path.strip("/"):
        raise RepositoryUrlError("bad_url", "the ssh address names no repository")
    # Kept in scp form: "host:path" is relative to the login's home, "ssh://host/path" is
    # not, so rewriting could change which repository is meant.
    return f"{user}{at}{host}:{path}"


def _local_not_allowed(url: str) -> RepositoryUrlError:
    return RepositoryUrlError(
        "local_not_allowed",
        f"'{url}' is a local repository, and local repositories are not allowed; "
        "push the repository to a public host and give its https:// URL",
    )


def _check_file_url(url: str, policy: RepositoryPolicy) -> str:
    if not policy.allow_local:
        raise _local_not_allowed(url)
    parts = _split(url)
    if parts.netloc not in ("", "localhost"):
        raise RepositoryUrlError(
            "bad_url", "a file:// URL must name a local path (file:///path/to/repo)"
        )
    if parts.query or parts.fragment:
        raise RepositoryUrlError("bad_url", "the repository URL has a '?' or '#' part")
    # git percent-decodes file:// URLs (connect.c: url_decode), so we do the same before
    # normalising; as_uri() encodes it again.
    path = unquote(parts.path)
    if not path.startswith("/"):
        raise RepositoryUrlError("bad_url", "a file:// URL must hold an absolute path")
    return Path(os.path.normpath(path)).as_uri()


def _check_local_path(url: str, policy: RepositoryPolicy) -> str:
    if not policy.allow_local:
        raise _local_not_allowed(url)
    # No "~" expansion: the path is read by a service, not by the user's shell.
    return Path(os.path.abspath(url)).as_uri()


def check_repository_url(url: str, policy: RepositoryPolicy) -> str:
    """Return the normalised URL git should fetch, or raise :class:`RepositoryUrlError`.

    >>> check_repository_url("https://GitHub.com:443/me/policy.git", RepositoryPolicy())
    'https://github.com/me/policy.git'
    """
    _refuse_bad_characters(url)
    if _TRANSPORT_PREFIX.match(url):
        transport = url.split("::", 1)[0]
        raise RepositoryUrlError(
            "scheme_not_allowed",
            f"the '{transport}::' transport is not allowed; give an https:// URL",
        )
    scheme_match = _SCHEME.match(url)
    if scheme_match:
        scheme = scheme_match.group(1).lower()
        if scheme == "https":
            return _check_https(url, policy)
        if scheme in _SSH_SCHEMES:
            return _check_ssh_url(url, policy)
        if scheme == "file":
            return _check_file_url(url, policy)
        hint = ""
        if scheme in ("http", "git"):
            hint = f" ({scheme}:// is unencrypted)"
        raise RepositoryUrlError(
            "scheme_not_allowed",
            f"{scheme}:// URLs are not allowed{hint}; give an https:// URL",
        )
    # git's rule (connect.c: url_is_local_not_ssh): a ':' before any '/' means ssh.
    colon, slash = url.find(":"), url.find("/")
    if colon != -1 and (slash == -1 or colon < slash):
        return _check_scp_like(url, policy)
    return _check_local_path(url, policy)


def is_full_sha(ref: str) -> bool:
    """A full SHA-1 commit id (40 hex digits)."""
    return len(ref) == 40 and bool(_HEX.match(ref))


def is_short_sha(ref: str) -> bool:
    """An abbreviated commit id (7-39 hex digits). It may also be a branch or tag name."""
    return 7 <= len(ref) < 40 and bool(_HEX.match(ref))


def _bad_ref(ref: str, why: str) -> RepositoryUrlError:
    shown = ref if ref.isprintable() else repr(ref)
    return RepositoryUrlError(
        "bad_ref", f"ref '{shown}' is not a valid branch, tag or commit: {why}"
    )


def check_ref(ref: str) -> str:
    """Return ``ref`` if it is a usable branch, tag or commit, else raise
    :class:`RepositoryUrlError` (reason "bad_ref").

    Implements ``git check-ref-format --allow-onelevel`` plus: no leading '-' (it would be
    read as an option), at most 255 characters. "HEAD" means the default branch; 7-40 hex
    digits may be a commit id.
    """
    if not ref:
        raise _bad_ref(ref, "it is empty; give a branch, tag or commit")
    if len(ref) > _MAX_REF_LENGTH:
        raise _bad_ref(ref[:40] + "...", f"it is longer than {_MAX_REF_LENGTH} characters")
    if ref.startswith("-"):
        raise _bad_ref(ref, "it starts with '-'")
    for ch in ref:
        if ch.isspace() or unicodedata.category(ch).startswith("C"):
            raise _bad_ref(ref, "it contains whitespace or control characters")
        if ch in "~^:?*[\\":
            raise _bad_ref(ref, f"it contains '{ch}'")
    if ".." in ref:
        raise _bad_ref(ref, "it contains '..'")
    if "@{" in ref or ref == "@":
        raise _bad_ref(ref, "it contains '@{' or is '@'")
    if ref.startswith("/") or ref.endswith("/") or "//" in ref:
        raise _bad_ref(ref, "it starts or ends with '/' or contains '//'")
    if ref.endswith("."):
        raise _bad_ref(ref, "it ends with '.'")
    for component in ref.split("/"):
        if component.startswith("."):
            raise _bad_ref(ref, "a part starts with '.'")
        if component.endswith(".lock"):
            raise _bad_ref(ref, "a part ends with '.lock'")
    return ref
