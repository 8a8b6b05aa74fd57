# nginx from Debian's own package, for hosts that cannot pull nginx:1.27-alpine (no image registry).
# docker/compose.yaml mounts docker/nginx.conf at /etc/nginx/conf.d/default.conf; wget is for the
# proxy's healthcheck, as in the Alpine image.
ARG BASE_IMAGE=localhost/deci-base:bookworm
FROM ${BASE_IMAGE}
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends nginx-light wget \
    && rm -rf /var/lib/apt/lists/* \
    && rm -f /etc/nginx/sites-enabled/default \
    && sed -i '/include \/etc\/nginx\/conf.d\/\*.conf;/d' /etc/nginx/nginx.conf \
    && ln -sf /dev/stdout /var/log/nginx/access.log && ln -sf /dev/stderr /var/log/nginx/error.log
COPY nginx-entrypoint.sh /usr/local/bin/nginx-entrypoint
EXPOSE 8000
STOPSIGNAL SIGQUIT
CMD ["/usr/local/bin/nginx-entrypoint"]
