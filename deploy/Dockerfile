# One image for every Parkwise service: `docker run IMAGE <parkwise command>`.

# the web clients, built from npm packages (nothing of them is committed)
FROM node:20-slim AS web
WORKDIR /app/web
COPY web/package.json web/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY web/build.mjs ./
COPY web/src ./src
RUN node build.mjs

FROM python:3.11-slim

# the tracking service's compiled kernels are cached outside the (read-only) source tree
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    NUMBA_CACHE_DIR=/app/cache/numba
WORKDIR /app

# the locked runtime dependencies, exactly (`make lock` writes them from pyproject.toml)
COPY requirements/runtime.txt ./requirements/
RUN pip install --no-deps -r requirements/runtime.txt

COPY pyproject.toml README.md ./
COPY shared ./shared
COPY gateway ./gateway
COPY services ./services
COPY field ./field
COPY deploy ./deploy
COPY --from=web /app/web/dist ./web/dist
# the project alone (its dependencies are in); no bench/ and no bench extra: the image runs
# the services, the feed and the replayer, and has no `parkwise bench`
# (and the kernels compiled once here, not at each service's first start)
RUN pip install --no-deps -e . && python -m field.replay.demo /app/var/traces \
    && python -c "from services.tracking.localization.road_constraint import warm_up; warm_up()"

RUN useradd --system --uid 10001 parkwise && mkdir -p /app/var /app/cache \
    && chown -R parkwise /app/var /app/cache
USER parkwise

ENTRYPOINT ["parkwise"]
CMD ["--help"]
