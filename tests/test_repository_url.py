"""URL and ref policy: what a job may name, table-driven. No git, no network."""

from __future__ import annotations

from pathlib import Path

import pytest

from trifinger_cluster.policy_interface.repository_url import (
    RepositoryPolicy,
    RepositoryUrlError,
    check_ref,
    check_repository_url,
    is_full_sha,
    is_short_sha,
)

DEFAULT = RepositoryPolicy()
LOCAL = RepositoryPolicy(allow_local=True)
SSH = RepositoryPolicy(allow_ssh=True)
TWO_HOSTS = RepositoryPolicy(allowed_hosts=("github.com", "git.example.org"))


@pytest.mark.parametrize(
    ("url", "policy", "expected"),
    [
        ("https://github.com/me/policy", DEFAULT, "https://github.com/me/policy"),
        ("https://github.com/me/policy.git", DEFAULT, "https://github.com/me/policy.git"),
        ("https://GitHub.COM/me/policy", DEFAULT, "https://github.com/me/policy"),
        ("HTTPS://github.com/me/policy", DEFAULT, "https://github.com/me/policy"),
        ("https://github.com:443/me/policy", DEFAULT, "https://github.com/me/policy"),
        ("https://git.example.org/a/b", TWO_HOSTS, "https://git.example.org/a/b"),
        ("https://github.com/me/my%20policy", DEFAULT, "https://github.com/me/my%20policy"),
        # allowed_hosts is compared case-insensitively on both sides
        (
            "https://github.com/a/b",
            RepositoryPolicy(allowed_hosts=("GitHub.com",)),
            "https://github.com/a/b",
        ),
        ("file:///srv/repos/policy", LOCAL, "file:///srv/repos/policy"),
        ("file://localhost/srv/repos/policy", LOCAL, "file:///srv/repos/policy"),
        ("file:///srv/repos/../repos/policy", LOCAL, "file:///srv/repos/policy"),
        ("file:///srv/my%20repo", LOCAL, "file:///srv/my%20repo"),
        ("/srv/repos/policy", LOCAL, "file:///srv/repos/policy"),
        ("/srv/repos/policy/", LOCAL, "file:///srv/repos/policy"),
        ("ssh://git@github.com/me/policy.git", SSH, "ssh://git@github.com/me/policy.git"),
        ("ssh://git@github.com:22/me/p.git", SSH, "ssh://git@github.com/me/p.git"),
        ("git+ssh://git@github.com/me/p.git", SSH, "ssh://git@github.com/me/p.git"),
        ("git@github.com:me/policy.git", SSH, "git@github.com:me/policy.git"),
        ("git@GitHub.com:me/policy.git", SSH, "git@github.com:me/policy.git"),
        ("github.com:me/policy.git", SSH, "github.com:me/policy.git"),
    ],
)
def test_accepted_urls_are_normalised(url: str, policy: RepositoryPolicy, expected: str) -> None:
    assert check_repository_url(url, policy) == expected


def test_relative_local_path_becomes_absolute_file_url(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert check_repository_url("repos/policy", LOCAL) == (tmp_path / "repos/policy").as_uri()
    assert check_repository_url("./policy", LOCAL) == (tmp_path / "policy").as_uri()


@pytest.mark.parametrize(
    ("url", "policy", "reason", "in_message"),
    [
        # empty, whitespace, control characters
        ("", DEFAULT, "bad_url", "empty"),
        ("   ", DEFAULT, "bad_url", "empty"),
        (" https://github.com/a/b", DEFAULT, "bad_url", "whitespace"),
        ("https://github.com/a/b\n", DEFAULT, "bad_url", "whitespace"),
        ("https://github.com/a/b\nhttps://evil.com/x", DEFAULT, "bad_url", "line breaks"),
        ("https://github.com/a\tb", DEFAULT, "bad_url", "whitespace"),
        ("https://github.com/a/b\x00", DEFAULT, "bad_url", "control"),
        ("https://github.com/a/b\x1b[31m", DEFAULT, "bad_url", "control"),
        ("https://github.com/a\u200b/b", DEFAULT, "bad_url", "control"),  # zero-width space
        ("https://github.com/" + "a" * 3000, DEFAULT, "bad_url", "longer"),
        # option injection
        ("--upload-pack=touch /tmp/pwned", DEFAULT, "bad_url", "'-'"),
        ("-u", LOCAL, "bad_url", "'-'"),
        # transport::address
        ("ext::sh -c touch% /tmp/pwned", DEFAULT, "bad_url", "whitespace"),
        ("ext::sh%20-c%20id", DEFAULT, "scheme_not_allowed", "ext::"),
        (
            "ext::sh%20-c%20id",
            RepositoryPolicy(allow_local=True, allow_ssh=True),
            "scheme_not_allowed",
            "ext::",
        ),
        ("fd::17", DEFAULT, "scheme_not_allowed", "fd::"),
        ("https::github.com/a/b", DEFAULT, "scheme_not_allowed", "https::"),
        ("testgit::/tmp/x", LOCAL, "scheme_not_allowed", "testgit::"),
        # credentials
        ("https://user:ghp_SECRET@github.com/a/b", DEFAULT, "bad_url", "credentials"),
        ("https://ghp_SECRET@github.com/a/b", DEFAULT, "bad_url", "credentials"),
        ("https://github.com@evil.com/a/b", DEFAULT, "bad_url", "credentials"),
        ("ssh://git:SECRET@github.com/a/b", SSH, "bad_url", "credentials"),
        # plain and other schemes
        ("http://github.com/a/b", DEFAULT, "scheme_not_allowed", "unencrypted"),
        ("git://github.com/a/b", DEFAULT, "scheme_not_allowed", "unencrypted"),
        ("ftp://github.com/a/b", DEFAULT, "scheme_not_allowed", "https://"),
        ("rsync://github.com/a/b", DEFAULT, "scheme_not_allowed", "https://"),
        # hosts and ports
        (
            "https://gitlab.com/a/b",
            DEFAULT,
            "host_not_allowed",
            "host gitlab.com is not allowed; allowed hosts: github.com",
        ),
        ("https://github.com.evil.com/a/b", DEFAULT, "host_not_allowed", "github.com.evil.com"),
        ("https://evil.com/github.com/a/b", DEFAULT, "host_not_allowed", "evil.com"),
        ("https://github.com./a/b", DEFAULT, "bad_url", "not a valid host name"),
        ("https://127.0.0.1/a/b", DEFAULT, "host_not_allowed", "127.0.0.1"),
        ("https://[::1]/a/b", DEFAULT, "bad_url", "host name"),
        ("https://github.com:8443/a/b", DEFAULT, "host_not_allowed", "port 8443"),
        ("https://github.com:0/a/b", DEFAULT, "host_not_allowed", "port 0"),
        ("https://github.com:99999/a/b", DEFAULT, "bad_url", "parsed"),
        ("https://github.com:x/a/b", DEFAULT, "bad_url", "parsed"),
        (
            "https://gitlab.com/a/b",
            RepositoryPolicy(allowed_hosts=()),
            "host_not_allowed",
            "(none)",
        ),
        ("https:///a/b", DEFAULT, "bad_url", "no host"),
        ("https://github.com", DEFAULT, "bad_url", "OWNER/REPO"),
        ("https://github.com/", DEFAULT, "bad_url", "OWNER/REPO"),
        ("https://github.com/a/b?x=1", DEFAULT, "bad_url", "'?'"),
        ("https://github.com/a/b#main", DEFAULT, "bad_url", "'#'"),
        ("https://github.com\\@evil.com/a/b", DEFAULT, "bad_url", "backslash"),
        # ssh
        ("ssh://git@github.com/a/b", DEFAULT, "ssh_not_allowed", "https://"),
        ("git+ssh://git@github.com/a/b", DEFAULT, "ssh_not_allowed", "https://"),
        ("git@github.com:a/b.git", DEFAULT, "ssh_not_allowed", "https://github.com/OWNER/REPO"),
        ("github.com:a/b.git", DEFAULT, "ssh_not_allowed", "ssh"),
        ("ssh://git@gitlab.com/a/b", SSH, "host_not_allowed", "gitlab.com"),
        ("git@gitlab.com:a/b", SSH, "host_not_allowed", "gitlab.com"),
        ("ssh://-oProxyCommand=x@github.com/a/b", SSH, "bad_url", "'-'"),
        ("-oProxyCommand=x:a/b", SSH, "bad_url", "'-'"),
        ("git@-oProxyCommand=x:a/b", SSH, "bad_url", "'-'"),
        ("ssh://git@github.com:2222/a/b", SSH, "host_not_allowed", "2222"),
        ("git@github.com:", SSH, "bad_url", "no repository"),
        # local
        ("file:///srv/repo", DEFAULT, "local_not_allowed", "push the repository"),
        ("FILE:///srv/repo", DEFAULT, "local_not_allowed", "local"),
        ("/srv/repo", DEFAULT, "local_not_allowed", "local"),
        ("./repo", DEFAULT, "local_not_allowed", "local"),
        ("repo", DEFAULT, "local_not_allowed", "local"),
        ("../../etc", DEFAULT, "local_not_allowed", "local"),
        ("~/repo", DEFAULT, "local_not_allowed", "local"),
        ("file://otherhost/srv/repo", LOCAL, "bad_url", "local path"),
        ("file:///srv/repo?x", LOCAL, "bad_url", "'?'"),
        # local does not open the other doors
        ("https://gitlab.com/a/b", LOCAL, "host_not_allowed", "gitlab.com"),
        ("git@github.com:a/b", LOCAL, "ssh_not_allowed", "ssh"),
        ("file:///srv/repo", SSH, "local_not_allowed", "local"),
    ],
)
def test_refused_urls(url: str, policy: RepositoryPolicy, reason: str, in_message: str) -> None:
    with pytest.raises(RepositoryUrlError) as info:
        check_repository_url(url, policy)
    assert info.value.reason == reason, str(info.value)
    assert in_message in str(info.value)


@pytest.mark.parametrize(
    "url",
    [
        "https://user:ghp_SECRET@github.com/a/b",
        "https://ghp_SECRET@github.com/a/b",
        "https://ghp_SECRET:x-oauth-basic@github.com/a/b",
        "ssh://git:ghp_SECRET@github.com/a/b",
    ],
)
def test_credentials_are_not_echoed(url: str) -> None:
    with pytest.raises(RepositoryUrlError) as info:
        check_repository_url(url, SSH)
    assert "SECRET" not in str(info.value)
    assert "SECRET" not in repr(info.value.args)


def test_error_is_a_value_error_with_reason() -> None:
    with pytest.raises(ValueError, match="not allowed") as info:
        check_repository_url("https://gitlab.com/a/b", TWO_HOSTS)
    assert isinstance(info.value, RepositoryUrlError)
    assert "allowed hosts: github.com, git.example.org" in str(info.value)


@pytest.mark.parametrize(
    "ref",
    [
        "main",
        "HEAD",
        "feature/x",
        "release-1.2",
        "v1.0.0",
        "refs/heads/main",
        "refs/tags/v1",
        "user@host",  # '@' alone in a name is fine; only "@{" and "@" are not
        "a" * 255,
        "deadbee",
        "0123456789abcdef0123456789abcdef01234567",
        "0123456789ABCDEF0123456789ABCDEF01234567",
    ],
)
def test_accepted_refs(ref: str) -> None:
    assert check_ref(ref) == ref


@pytest.mark.parametrize(
    ("ref", "in_message"),
    [
        ("", "empty"),
        ("-main", "'-'"),
        ("--upload-pack=x", "'-'"),
        ("main..dev", "'..'"),
        ("..", "'..'"),
        ("main@{1}", "'@{'"),
        ("@", "'@'"),
        ("main branch", "whitespace"),
        ("main\n", "whitespace"),
        ("ma\x00in", "control"),
        ("ma\x7fin", "control"),
        ("main~1", "'~'"),
        ("main^", "'^'"),
        ("a:b", "':'"),
        ("a?", "'?'"),
        ("a*", "'*'"),
        ("a[b", "'['"),
        ("a\\b", "'\\'"),
        ("/main", "'/'"),
        ("main/", "'/'"),
        ("a//b", "'//'"),
        ("main.", "ends with '.'"),
        (".hidden", "starts with '.'"),
        ("feature/.x", "starts with '.'"),
        ("main.lock", ".lock"),
        ("refs/heads/x.lock/y", ".lock"),
        ("a" * 256, "longer"),
    ],
)
def test_refused_refs(ref: str, in_message: str) -> None:
    with pytest.raises(RepositoryUrlError) as info:
        check_ref(ref)
    assert info.value.reason == "bad_ref"
    assert in_message in str(info.value)
    assert "branch, tag or commit" in str(info.value)


@pytest.mark.parametrize(
    ("ref", "full", "short"),
    [
        ("0123456789abcdef0123456789abcdef01234567", True, False),
        ("0123456", False, True),
        ("012345", False, False),
        ("0123456789abcdef0123456789abcdef0123456", False, True),
        ("0123456789abcdef0123456789abcdef012345678", False, False),
        ("main", False, False),
        ("beefcafe", False, True),  # may also be a branch: fetch prefers a ref of that name
        ("g123456", False, False),
    ],
)
def test_sha_shapes(ref: str, full: bool, short: bool) -> None:
    assert is_full_sha(ref) is full
    assert is_short_sha(ref) is short
