FROM python:3.11-slim
WORKDIR /srv/navloc
COPY pyproject.toml README.md alembic.ini ./
COPY app app
COPY ml ml
COPY migrations migrations
# Pin torch as everywhere else; point pip at a CPU-only index here to keep the image small.
RUN pip install --no-cache-dir torch==2.13.0 && pip install --no-cache-dir .
ENV NAVLOC_DATA_DIR=/data
EXPOSE 8000
CMD ["navloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
