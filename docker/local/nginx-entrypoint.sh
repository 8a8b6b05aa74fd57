#!/bin/sh
# docker/nginx.conf names Docker's DNS (127.0.0.11); other engines (podman's aardvark-dns) answer
# on the address in the container's /etc/resolv.conf. Use that one: under Docker it is 127.0.0.11.
set -eu
ns=$(awk '$1 == "nameserver" { print $2; exit }' /etc/resolv.conf)
for conf in /etc/nginx/conf.d/*.conf; do
    [ -e "$conf" ] || continue
    sed "s/resolver 127\.0\.0\.11\([ ;]\)/resolver ${ns:-127.0.0.11}\1/" "$conf" \
        > "/etc/nginx/sites-enabled/$(basename "$conf")"
done
exec nginx -g "daemon off;"
