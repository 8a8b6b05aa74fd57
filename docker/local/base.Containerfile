# The local base: the debootstrapped Debian bookworm (python3 3.11, python3-venv) plus the build
# host's CA bundle, so that pip inside `podman build` trusts what the host trusts (a host behind a
# TLS-inspecting proxy reaches PyPI only that way). build-images.sh puts the bundle in the context.
ARG ROOTFS_IMAGE=localhost/deci-rootfs:bookworm
FROM ${ROOTFS_IMAGE}
COPY ca-certificates.crt /etc/ssl/certs/ca-certificates.crt
ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    LANG=C.UTF-8 \
    SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt
CMD ["/bin/bash"]
