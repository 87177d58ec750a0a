"""TLS for the replay service: the files ``flappy-dist certs`` makes, and, when a client cannot
connect, what went wrong (gRPC itself only says UNAVAILABLE)."""

import datetime
import ipaddress
import pathlib
import socket
import ssl

PROBE_S = 3.0  # the longest a diagnosis may take


def diagnose(address: str, security, timeout: float) -> str:
    """Why a channel to ``address`` did not come up, found with a plain socket and ``ssl``."""
    host, _, port = address.rpartition(":")
    host = host.strip("[]")
    wait = min(timeout, PROBE_S)
    try:
        sock = socket.create_connection((host, int(port)), timeout=wait)
    except OSError as error:
        return (
            f"nothing accepts connections there ({error.strerror or error}): is "
            "`flappy-dist server` running there, on that port?"
        )
    with sock:
        if security.tls_ca is None:
            return _plaintext_against(sock, host)
        return _tls_against(sock, host, security, wait)


def _plaintext_against(sock: socket.socket, host: str) -> str:
    context = ssl.create_default_context()
    context.check_hostname, context.verify_mode = False, ssl.CERT_NONE
    try:
        with context.wrap_socket(sock, server_hostname=host):
            pass
    except (OSError, ssl.SSLError):
        return "something accepts connections there but does not answer as a replay server"
    return (
        "the server there uses TLS and this client does not: give --tls-ca with the CA that "
        "signed the server's certificate (`flappy-dist certs` makes one)"
    )


def _tls_against(sock: socket.socket, host: str, security, wait: float) -> str:
    try:
        context = ssl.create_default_context(cafile=security.tls_ca)
        if security.tls_cert:
            context.load_cert_chain(security.tls_cert, security.tls_key)
    except (OSError, ssl.SSLError) as error:
        return f"the TLS files given cannot be used: {error}"
    context.set_alpn_protocols(["h2"])
    try:
        with context.wrap_socket(sock, server_hostname=host) as tls:
            tls.settimeout(min(wait, 1.0))
            try:  # with TLS 1.3 a refused client certificate shows on the first read
                closed = tls.recv(1) == b""
            except TimeoutError:
                closed = False
        if closed and not security.tls_cert:
            return (
                "the server closed the connection after the TLS handshake: it requires a client "
                "certificate (mutual TLS): give --tls-cert and --tls-key, signed by the server's "
                "--tls-client-ca"
            )
        if closed:
            return (
                "the server closed the connection after the TLS handshake: it refused this "
                "client's certificate (its --tls-client-ca did not sign it)"
            )
    except ssl.SSLCertVerificationError as error:
        return (
            f"the server's certificate does not check against --tls-ca {security.tls_ca}: "
            f"{error.verify_message} (a wrong CA, or a certificate made for other --hosts)"
        )
    except ssl.SSLError as error:
        reason = f"{error.reason or ''} {error}".upper()
        if "WRONG_VERSION_NUMBER" in reason or "RECORD_LAYER_FAILURE" in reason:
            return "the server there speaks plaintext, not TLS: drop --tls-ca"
        if "CERTIFICATE_REQUIRED" in reason:
            return (
                "the server requires a client certificate (mutual TLS): give --tls-cert and "
                "--tls-key, signed by the server's --tls-client-ca"
            )
        if "UNKNOWN_CA" in reason or "BAD_CERTIFICATE" in reason:
            return (
                "the server refused this client's certificate: its --tls-client-ca did not sign it"
            )
        return f"the TLS handshake failed: {error}"
    except OSError as error:
        return f"the connection broke during the TLS handshake: {error}"
    return "TLS works there, but the server did not answer as a replay server in time"


def make_certs(folder, hosts: list[str], days: int = 365) -> dict[str, pathlib.Path]:
    """A CA, a server certificate for ``hosts`` (names and IP addresses) and a client
    certificate with their keys, as PEM files in ``folder``; returns their paths by name. The
    CA's key is dropped once both are signed, so that nothing else can be signed with it."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)

    def name(common: str) -> x509.Name:
        return x509.Name(
            [
                x509.NameAttribute(NameOID.ORGANIZATION_NAME, "flappy-dist"),
                x509.NameAttribute(NameOID.COMMON_NAME, common),
            ]
        )

    def certificate(subject, key, issuer, issuer_key, extensions):
        builder = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(issuer)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
        )
        # Key identifiers and usage: Python 3.13's ssl checks strictly (VERIFY_X509_STRICT)
        # and refuses certificates without them.
        public = key.public_key()
        extensions = [
            *extensions,
            (x509.SubjectKeyIdentifier.from_public_key(public), False),
            (x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()), False),
        ]
        for extension, critical in extensions:
            builder = builder.add_extension(extension, critical=critical)
        return builder.sign(issuer_key, hashes.SHA256())

    def usage(ca: bool) -> tuple:
        flags = dict.fromkeys(
            ("content_commitment", "key_encipherment", "data_encipherment", "key_agreement"),
            False,
        )
        flags.update(encipher_only=False, decipher_only=False)
        return (
            x509.KeyUsage(digital_signature=not ca, key_cert_sign=ca, crl_sign=ca, **flags),
            True,
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name("flappy-dist CA")
    ca = certificate(
        ca_name,
        ca_key,
        ca_name,
        ca_key,
        [(x509.BasicConstraints(ca=True, path_length=0), True), usage(ca=True)],
    )
    names = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    leaf = [(x509.BasicConstraints(ca=False, path_length=None), True), usage(ca=False)]
    server_key = ec.generate_private_key(ec.SECP256R1())
    server = certificate(
        name(hosts[0]),
        server_key,
        ca_name,
        ca_key,
        [
            *leaf,
            (x509.SubjectAlternativeName(names), False),
            (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), False),
        ],
    )
    client_key = ec.generate_private_key(ec.SECP256R1())
    client = certificate(
        name("flappy-dist client"),
        client_key,
        ca_name,
        ca_key,
        [*leaf, (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), False)],
    )
    written = {}
    for stem, cert, key in (
        ("ca", ca, None),  # its key is not kept: new certificates come with a new CA
        ("server", server, server_key),
        ("client", client, client_key),
    ):
        written[f"{stem}.pem"] = folder / f"{stem}.pem"
        written[f"{stem}.pem"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        if key is None:
            continue
        written[f"{stem}.key"] = folder / f"{stem}.key"
        written[f"{stem}.key"].write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )
        written[f"{stem}.key"].chmod(0o600)
    return written
